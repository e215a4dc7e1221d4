"""Where the time of one SAC update goes at the suite's ``cpu`` sizes, and what the usual fixes would buy there.

1. **Profile.** ``model.train(1, 128)`` under ``torch.profiler`` (after ``learn(1)`` filled the model buffer), the
   self time of every op grouped into matrix products, the GRU's other ops, elementwise ops, concatenations and copies,
   the optimiser steps, and the rest. The matrix products' own FLOP rate is the bound of the share of the peak
   reachable without a faster matrix-product library: if everything that is not a matrix product took no time, the
   update would run at the matrix products' own rate.
2. **Alternatives**, each beside what the update does now, at the update's shapes, timed in this run:
   - the twin critics as one batched network (weights ``[2, in, out]``, ``baddbmm``, as EDAC/REDQ run them) against
     two MLPs, forward and backward;
   - Adam's fused step (the default) against its per-tensor loop;
   - ``torch.compile`` of the critic MLPs (``--compile``: its compilation takes about half a minute).

    python benchmarks/update_profile.py [--compile]

writes ``benchmarks/results/update_profile.{md,json}`` with the load average and the same-run peak of one
768x128 @ 128x128 product (the update's main shape).
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from collections import defaultdict
from pathlib import Path

import minari
import numpy as np
import torch as th
from throughput import matmul_flops, matmul_peak, per_call, synthetic_dataset
from torch import nn
from torch.profiler import ProfilerActivity, profile

from sb3_modap import MoDAP

RESULTS_DIR = Path(__file__).resolve().parent / "results"
CPU_SIZES = dict(
    n_models=5, n_init_models=7, rollout_length=5, rollout_horizon=50, rollout_batch_size=1000, rollout_freq=1000,
    real_ratio=0.05, actor_bc_coef=0.0, actor_average_tau=0.0, batch_size=128, diversity_batch_size=256,
    model_update_steps=20,
    policy_kwargs=dict(net_arch=[128, 128], gru_hidden_size=64),
    dynamics_kwargs=dict(net_arch=[200, 200, 200, 200], max_epochs=1),
)  # fmt: skip
MATMUL = {"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm"}
GRU_OPS = {"aten::sigmoid_", "aten::tanh_", "aten::sigmoid", "aten::tanh", "aten::_thnn_fused_gru_cell"}
COPIES = {"aten::cat", "aten::copy_", "aten::stack", "aten::index", "aten::_to_copy", "aten::clone"}


def category(name: str) -> str:
    if name in MATMUL:
        return "matrix products"
    if name in GRU_OPS:
        return "GRU gates"
    if name in COPIES:
        return "concatenations, copies, gathers"
    if "Optimizer" in name or name in {"aten::lerp_", "aten::addcdiv_", "aten::sqrt", "aten::_fused_adam_"}:
        return "optimiser steps"
    if name.startswith(("autograd::", "torch::autograd")):
        return "autograd bookkeeping"
    if name.startswith("aten::"):
        return "elementwise and other ops"
    return "other"


def profile_update(model: MoDAP, calls: int = 20) -> dict[str, float]:
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        model.train(calls, 128)
    shares: dict[str, float] = defaultdict(float)
    for event in prof.key_averages():
        shares[category(event.key)] += event.self_cpu_time_total / 1e6 / calls
    return dict(shares)


def critic_alternatives(rows: int, inputs: int, width: int, compile_too: bool) -> dict[str, float]:
    def mlp() -> nn.Sequential:
        return nn.Sequential(nn.Linear(inputs, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(), nn.Linear(width, 1))

    q1, q2 = mlp(), mlp()
    weights = [nn.Parameter(th.stack([q1[i].weight.detach().t(), q2[i].weight.detach().t()])) for i in (0, 2, 4)]
    biases = [nn.Parameter(th.stack([q1[i].bias.detach(), q2[i].bias.detach()]).unsqueeze(1)) for i in (0, 2, 4)]
    x = th.randn(rows, inputs)

    def separate() -> th.Tensor:
        return th.stack([q1(x), q2(x)])

    def batched() -> th.Tensor:
        h = x.expand(2, *x.shape)
        h = th.relu(th.baddbmm(biases[0], h, weights[0]))
        h = th.relu(th.baddbmm(biases[1], h, weights[1]))
        return th.baddbmm(biases[2], h, weights[2])

    assert th.allclose(separate(), batched(), atol=1e-5)
    cpu = th.device("cpu")
    out = {
        "two MLPs": min(per_call(lambda: separate().sum().backward(), 50, cpu) for _ in range(5)),
        "one batched network": min(per_call(lambda: batched().sum().backward(), 50, cpu) for _ in range(5)),
    }
    if compile_too:
        compiled = th.compile(separate)
        start = time.perf_counter()
        compiled().sum().backward()
        out["compile time (s)"] = time.perf_counter() - start
        out["two MLPs, torch.compile"] = min(per_call(lambda: compiled().sum().backward(), 50, cpu) for _ in range(5))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--compile", action="store_true", help="also time torch.compile of the critics")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    th.set_num_threads(1)
    os.environ.setdefault("MINARI_DATASETS_PATH", str(RESULTS_DIR / ".minari_bench"))
    dataset_id = "bench/hopper/synthetic0-v0"
    dataset = minari.load_dataset(dataset_id) if dataset_id in minari.list_local_datasets() else synthetic_dataset(20, 500, 0)
    cpu = th.device("cpu")
    models = {}
    default, loop = "fused Adam (default)", "per-tensor Adam"
    for name, optimizer_kwargs in ((default, {"fused": True}), (loop, {"fused": False})):
        kwargs = {**CPU_SIZES, "policy_kwargs": {**CPU_SIZES["policy_kwargs"], "optimizer_kwargs": optimizer_kwargs}}
        model = MoDAP("MlpGruPolicy", "Hopper-v5", dataset=dataset, diversity_regularizer=None, seed=0, device="cpu", **kwargs)
        model.learn(1)
        model.train(10, 128)
        models[name] = model
    seconds: dict[str, list[float]] = {name: [] for name in models}
    for index in range(6):  # ABBA rounds: a load that drifts weighs on both; the median of each
        for name in list(models) if index % 2 == 0 else list(models)[::-1]:
            seconds[name].append(per_call(lambda m=models[name]: m.train(1, 128), 50, cpu))
    best = {name: float(np.median(values)) for name, values in seconds.items()}
    model = models[default]
    flops = matmul_flops(lambda: model.train(1, 128), cpu)
    peak = matmul_peak(1, 768, 128, 128, cpu)
    shares = profile_update(model)
    profiled = sum(shares.values())
    matmul_rate = flops / shares["matrix products"]
    critics = critic_alternatives(640, 64 + 11 + 3, 128, args.compile)
    load = os.getloadavg()
    lines = [
        f"One thread, load average {load[0]:.2f}; the `cpu` protocol's sizes (128x128, GRU 64, minibatch 128 x 5 steps).",
        "",
        f"- Updates/s: {1 / best[default]:.1f} with Adam's fused step (the default), {1 / best[loop]:.1f} with its"
        f" per-tensor loop (fused: {best[loop] / best[default]:.2f}x).",
        f"- Matrix-product FLOPs per update: {flops / 1e9:.3f} G; same-run peak (768x128 @ 128x128): {peak / 1e9:.1f}"
        f" GFLOP/s; achieved {flops / best[default] / 1e9:.1f} GFLOP/s, **{flops / best[default] / peak:.0%} of the"
        " peak**.",
        f"- The matrix products alone, at the update's own shapes, run at {matmul_rate / 1e9:.1f} GFLOP/s,"
        f" **{matmul_rate / peak:.0%} of the peak**: the most any removal of the other ops could reach.",
        "",
        "| where the time goes (profiled, per update) | ms | share |",
        "| --- | ---: | ---: |",
    ]
    for name, value in sorted(shares.items(), key=lambda item: -item[1]):
        lines.append(f"| {name} | {value * 1e3:.2f} | {value / profiled:.0%} |")
    lines += ["", "| twin critics, forward + backward on 640 rows | ms |", "| --- | ---: |"]
    for name, value in critics.items():
        lines.append(f"| {name} | {value if 'compile time' in name else value * 1e3:.2f} |")
    RESULTS_DIR.mkdir(exist_ok=True)
    (RESULTS_DIR / "update_profile.md").write_text("\n".join(lines) + "\n")
    record = {"seconds": seconds, "flops": flops, "peak": peak, "profile_s": shares, "critics": critics}
    (RESULTS_DIR / "update_profile.json").write_text(json.dumps({**record, "load_average": load}, indent=1))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
